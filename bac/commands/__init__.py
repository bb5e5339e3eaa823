"""The subcommands of ``python -m bac``, one module each (``train``, ``eval_noise``,
``benchmark``, ``render``), and the flags they share (``flags``). Each module has
``add_parser(subparsers)`` and ``run(args) -> exit status``; ``bac.cli`` dispatches."""
