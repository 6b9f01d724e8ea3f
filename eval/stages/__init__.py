"""The stages of the pipeline as typed library functions: simulate's configuration, cloud,
calibrate, distort, correct.

``ctbench run`` / ``table`` / ``sweep`` (:mod:`eval.run`) chain them, and the subcommands of
:mod:`eval.cli` are thin typer wrappers over them. Each function checks its options (errors name
the command-line option), writes its output folder atomically and returns a result object; none
prints.
"""
