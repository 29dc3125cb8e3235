"""The ``safeplan`` command: the dispatcher (cli), and its train, graph, replay and experiment/evaluate subcommands."""
