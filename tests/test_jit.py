"""The compile notice of the Numba kernels."""

import types

from ems.jit import compile_notice, is_compiled


def _kernel(signatures, index):
    def load_index():
        if isinstance(index, Exception):
            raise index
        return index

    return types.SimpleNamespace(signatures=signatures,
                                 _cache=types.SimpleNamespace(_cache_file=types.SimpleNamespace(_load_index=load_index)))


def test_notice_only_when_a_kernel_must_compile(capsys):
    ready, on_disk, fresh, unknown = (_kernel(["sig"], {}), _kernel([], {"k": 1}), _kernel([], {}),
                                      _kernel([], OSError("unreadable")))
    assert is_compiled(ready, on_disk) and not is_compiled(ready, fresh) and not is_compiled(unknown)
    with compile_notice("the thing", ready, on_disk):
        pass
    assert capsys.readouterr().err == ""
    with compile_notice("the thing", ready, fresh):
        pass
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("ems: compiling the thing") and err[-1].startswith("ems: compiled the thing in")


def test_the_real_kernels_are_queried_without_error():
    from agents import fused
    from ems import dp

    assert isinstance(is_compiled(fused._episodes, dp._tabulate, dp._backward_kernel), bool)
