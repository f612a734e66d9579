"""The ``topnet`` tools: one module per subcommand, on top of the core.

Every module here provides ``add_arguments(parser)`` and ``run(args) -> int`` (or helps one
that does); :mod:`topnet_ros.commands.cli` dispatches to them. The core (everything in
``topnet_ros`` outside this folder and ``node.py``) never imports from here.
"""
