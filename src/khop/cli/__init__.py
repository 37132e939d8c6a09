"""The command line: the only code that knows argv, exit codes and what a command prints.

* :mod:`~khop.cli.main`: the parser and every command.
* :mod:`~khop.cli.terminal`: tables and progress on a terminal.
* :mod:`~khop.cli.study`, :mod:`~khop.cli.plot`, :mod:`~khop.cli.mpi`,
  :mod:`~khop.cli.deploy`: the commands of those layers.
"""
