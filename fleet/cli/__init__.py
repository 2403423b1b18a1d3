"""The `fleet` CLI: ``main`` (the console script) and one module per noun. Each noun module defines ``register(parser)`` (adds its verbs to the noun's
argparse parser, each verb with ``set_defaults(func=...)`` returning an exit code) and keeps
heavy imports (torch, zenoh) inside the functions so `fleet --help` stays fast."""
