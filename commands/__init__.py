"""The commands: `cocarry` (cli.py) and one module per subcommand.

The top layer: a command may import the server, recordings, web, clients and protocol;
nothing below imports a command (tests/test_layers.py checks).
"""
