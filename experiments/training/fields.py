"""How a configuration field is declared once: its default, help, section, constraint and command-line flag.

:func:`setting` wraps ``dataclasses.field`` and keeps everything else in the field's metadata, so that the one
validator (:func:`check_field`), the flag generator (:func:`add_arguments`) and the docs all read the same
declaration. A constraint is a small object that answers with an error message or ``None``, so that the
located ``error:`` lines stay what they were (``field 'lr': expected a learning rate in (0, 1], got 0``).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import MISSING, Field, field

SECTIONS = {
    "method": "learners and LAM",
    "learning": "learning and exploration schedules",
    "state": "tabular state and actions",
    "reward": "reward (defaults: the paper's)",
    "dqn": "DQN learners",
    "numerics": "numerics",
}


def setting(default, help: str, *, section: str, check=None, flag: str | None = None, batch: bool = False,
            dqn: str | None = None, cli: bool = True):
    """A declared field. ``batch``: every run of one batch must share it (it fixes shapes or the loop);
    ``dqn``: the name of the :class:`agents.dqn.settings.DQNSettings` field it sets; ``flag``: the command-line name
    when it is not ``--`` plus the field's name with dashes; ``cli=False``: set by a study file only."""
    if section not in SECTIONS:
        raise ValueError(f"unknown section {section!r}")
    meta = {"help": help, "section": section, "check": check, "flag": flag, "batch": batch, "dqn": dqn, "cli": cli}
    return field(default=default, metadata=meta)


# --- constraints ---------------------------------------------------------------------------------------------
class Range:
    """A number in an interval; ``low_open`` / ``high_open`` exclude an end; ``what`` names the quantity."""

    def __init__(self, low=None, high=None, *, low_open=False, high_open=False, what="a number"):
        self.low, self.high, self.low_open, self.high_open, self.what = low, high, low_open, high_open, what

    def __call__(self, v) -> str | None:
        ok = (self.low is None or (v > self.low if self.low_open else v >= self.low)) and \
             (self.high is None or (v < self.high if self.high_open else v <= self.high))
        return None if ok else f"expected {self.what} {self.describe()}, got {v!r}"

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return f"{'<' if self.high_open else '<='} {self.high:g}"


class OneOf:
    def __init__(self, *choices: str):
        self.choices = choices

    def __call__(self, v) -> str | None:
        return None if v in self.choices else f"expected one of {', '.join(self.choices)}, got {v!r}"


def at_least(n: int):
    def check(v) -> str | None:
        return None if v >= n else f"expected a whole number >= {n}, got {v!r}"

    check.minimum = n
    return check


PROBABILITY = Range(0.0, 1.0)


def soc0_values(text: str) -> tuple[str, tuple[float, ...]]:
    """The kind (``"one"``, ``"choice"`` or ``"range"``) and values of an initial-SoC spelling: ``0.5``,
    ``0.3,0.5,0.7`` (each episode draws one) or ``0.3:0.7`` (uniform); ValueError with the reason."""
    kind = "range" if ":" in text else "choice" if "," in text else "one"
    parts = text.split(":" if kind == "range" else ",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"expected an initial SoC as 0.5, 0.3,0.5,0.7 or 0.3:0.7, got {text!r}") from None
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"every initial SoC must lie in [0, 1], got {text!r}")
    if kind == "range" and (len(values) != 2 or not values[0] < values[1]):
        raise ValueError(f"a range of initial SoCs is LOW:HIGH with LOW < HIGH, got {text!r}")
    return kind, values


def split_soc0(text: str) -> tuple[float, str]:
    """``(soc0, soc0_draw)`` of an initial-SoC spelling: a single value has no draw; a list or range draws per
    episode, and its greedy evaluation starts at the middle (the mean of the list, the range's midpoint)."""
    kind, values = soc0_values(text.strip())
    if kind == "one":
        return values[0], ""
    middle = 0.5 * (values[0] + values[1]) if kind == "range" else sum(values) / len(values)
    return middle, text.strip()


class Soc0Draw:
    def __call__(self, v) -> str | None:
        if v == "":
            return None
        if not isinstance(v, str):
            return f"expected A,B,C or A:B, got {v!r}"
        try:
            kind, _ = soc0_values(v)
        except ValueError as exc:
            return str(exc)
        return None if kind != "one" else f"expected a list A,B,C or a range A:B, got {v!r}"


SOC0_DRAW = Soc0Draw()

GENERATED = "generated"
CYCLE_DRAW_BY = ("run", "episode")  # whose draw picks a training episode's cycle (TrainConfig.cycle_draw_by)
# the recipes of ems.cycles.generate.TRAINING_RECIPES, named here without importing it (it loads torch; the
# command line's errors must not wait for it); a test keeps the two equal
GENERATED_RECIPES = ("tow1", "tow2", "tow3", "tow4")


def cycle_entry(text: str) -> str:
    """One ``--cycle`` entry: a name or path as given, ``generated`` spelt ``generated:tow1`` (``generated:RECIPE``
    kept); ValueError for an unknown recipe."""
    if not isinstance(text, str):
        raise ValueError(f"expected a cycle name, a CSV path or generated[:RECIPE], got {text!r}")
    if text != GENERATED and not text.startswith(GENERATED + ":"):
        return text
    recipe = text[len(GENERATED) + 1:] if text != GENERATED else GENERATED_RECIPES[0]
    if recipe not in GENERATED_RECIPES:
        raise ValueError(f"expected generated or generated:RECIPE with RECIPE one of {', '.join(GENERATED_RECIPES)}, "
                         f"got {text!r}")
    return f"{GENERATED}:{recipe}"


def generated_recipe(entry: str) -> str | None:
    """The recipe of a normalized ``generated:RECIPE`` entry (:func:`cycle_entry`), else ``None``."""
    return entry[len(GENERATED) + 1:] if entry.startswith(GENERATED + ":") else None


def split_cycles(entries) -> tuple[str, tuple[str, ...]]:
    """``(cycle, cycle_draw)`` of the ``--cycle`` entries: one named cycle draws nothing; several, or a generated
    one, draw per episode, and the greedy evaluation runs on the first entry (for ``generated:RECIPE``: the shipped
    cycle RECIPE)."""
    entries = tuple(cycle_entry(e) for e in ((entries,) if isinstance(entries, str) else entries))
    if not entries:
        raise ValueError("expected at least one cycle")
    if len(entries) == 1 and generated_recipe(entries[0]) is None:
        return entries[0], ()
    return generated_recipe(entries[0]) or entries[0], entries


class CycleDraw:
    def __call__(self, v) -> str | None:
        if v == ():
            return None
        try:
            normal = tuple(cycle_entry(e) for e in v)
        except ValueError as exc:
            return str(exc)
        if normal != tuple(v):
            return f"expected generated:RECIPE for a generated cycle, got {list(v)!r}"
        if len(v) == 1 and generated_recipe(v[0]) is None:
            return f"a draw needs two or more cycles or a generated one, got {list(v)!r}"
        return None


CYCLE_DRAW = CycleDraw()


# --- kinds, from the annotation ------------------------------------------------------------------------------
def kind_of(f: Field) -> str:
    t = str(f.type).replace(" ", "")
    return {"str": "str", "int": "int", "float": "float", "bool": "bool", "tuple[str,...]": "names",
            "tuple[int,...]": "ints", "tuple[float,...]|None": "numbers",
            "float|None": "float_or_none"}[t]


def check_kind(kind: str, v) -> str | None:
    """The type part of a field's check (the message today's ``error:`` lines carry)."""
    if kind == "str" and not isinstance(v, str):
        return f"expected text, got {v!r}"
    if kind == "int" and (not isinstance(v, int) or isinstance(v, bool)):
        return f"expected a whole number, got {v!r}"
    if kind == "float" and (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)):
        return f"expected a finite number, got {v!r}"
    if kind == "float_or_none" and v is not None:
        return check_kind("float", v)
    if kind == "names" and (not isinstance(v, tuple) or not all(isinstance(x, str) for x in v)):
        return f"expected a list of names, got {v!r}"
    if kind == "ints" and (not isinstance(v, tuple) or not all(isinstance(x, int) and not isinstance(x, bool)
                                                               and x >= 1 for x in v)):
        return f"expected a list of whole numbers >= 1, got {v!r}"
    if kind == "bool" and not isinstance(v, bool):
        return f"expected true or false, got {v!r}"
    if kind == "numbers" and v is not None and (
            not isinstance(v, tuple) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                and math.isfinite(x) for x in v)):
        return f"expected a list of numbers, got {v!r}"
    return None


def check_field(f: Field, v) -> str | None:
    """The one validator of one field: its kind, then its declared constraint."""
    message = check_kind(kind_of(f), v)
    if message is None and f.metadata.get("check") is not None and v is not None:
        message = f.metadata["check"](v)
    return message


# --- command-line flags, generated ---------------------------------------------------------------------------
def flag_of(f: Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def _number(parse, what):
    def convert(text: str):
        try:
            return parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None

    return convert


def add_arguments(parser: argparse.ArgumentParser, declared: tuple[Field, ...], skip: tuple[str, ...] = ()) -> None:
    """One flag per declared field (sections as argument groups), default ``None`` (= not given), with the
    field's default shown in the help; the values are checked by the configuration's validator."""
    groups = {}
    for f in declared:
        meta = f.metadata
        if not meta.get("cli", True) or f.name in skip:
            continue
        if meta["section"] not in groups:
            groups[meta["section"]] = parser.add_argument_group(SECTIONS[meta["section"]])
        group = groups[meta["section"]]
        kind = kind_of(f)
        default = f.default if f.default is not MISSING else None
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        help_text = f"{meta['help']} (default: {shown if shown not in ('', None) else 'none'})"
        kwargs = {"dest": f.name, "default": None, "help": help_text.replace("%", "%%")}
        check = meta.get("check")
        if isinstance(check, OneOf):
            kwargs["choices"] = check.choices
        if kind == "bool":  # --flag / --no-flag
            kwargs.update(action=argparse.BooleanOptionalAction)
        elif kind == "int":
            kwargs.update(type=_number(int, "a whole number"))
        elif kind == "float" and f.name == "soc0":  # 0.5, a list 0.3,0.5,0.7 or a range 0.3:0.7
            kwargs.update(type=_soc0_flag)
        elif f.name == "cycle":  # repeatable: each training episode draws one (split by split_cycles)
            kwargs.update(type=_cycle_flag, action="append", metavar="CYCLE")
        elif kind in ("float", "float_or_none"):
            kwargs.update(type=_number(float, "a number"))
        elif kind == "ints":
            kwargs.update(type=_number(int, "a whole number"), nargs="*")
        elif kind == "numbers":
            kwargs.update(type=_number(float, "a number"), nargs="+")
        elif kind == "names":
            kwargs.update(action="append", metavar="NAME")
        group.add_argument(flag_of(f), **kwargs)


def _soc0_flag(text: str):
    """``--soc0``: a float, or the text of a list or range (split by :func:`split_soc0` into ``soc0_draw``)."""
    try:
        kind, values = soc0_values(text.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return values[0] if kind == "one" else text.strip()


def _cycle_flag(text: str) -> str:
    """``--cycle``: a name, a path or ``generated[:RECIPE]`` (normalized by :func:`cycle_entry`)."""
    try:
        return cycle_entry(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def given(args: argparse.Namespace, declared: tuple[Field, ...]) -> dict:
    """The declared fields the user gave on the command line (lists as tuples)."""
    out = {}
    for f in declared:
        v = getattr(args, f.name, None)
        if v is not None:
            out[f.name] = tuple(v) if isinstance(v, list) else v
    if isinstance(out.get("soc0"), str):  # --soc0 A,B,C or A:B
        out["soc0"], out["soc0_draw"] = split_soc0(out["soc0"])
    if "cycle" in out:  # --cycle given once or more: it replaces a --config file's cycles, draw included
        out["cycle"], out["cycle_draw"] = split_cycles(out["cycle"])
    return out
