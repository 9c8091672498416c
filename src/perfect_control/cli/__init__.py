"""The ``perfect-control`` console script: argument parser, one function per subcommand, ``main``.
"""
