"""Entry points: the ``ems`` command line, trainers, studies and reports."""
