"""Sub-commands of the ``seaservo`` CLI, one module each.

Each module exposes ``HELP: str``, ``add_arguments(parser)`` and ``run(args) -> int``;
``seaservo.cli`` lists them in ``COMMANDS``.
"""
