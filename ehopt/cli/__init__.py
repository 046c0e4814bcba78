"""The ``ehopt`` command line: one module per command, thin layers over the library.

May import: any subpackage.
"""

from ehopt.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
