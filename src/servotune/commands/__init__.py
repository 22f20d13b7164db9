"""Sub-commands of the ``servotune`` CLI, one module per capability.

Each module has ``register(subparsers)`` that adds its parser and sets ``func`` to a
function ``(args) -> exit code``. They stay thin: parse, call the library, print/write.
"""
