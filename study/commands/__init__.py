"""Sub-commands of ``study``, one module per topic, each with ``register(sub, groups)``.

A command function receives the parsed ``argparse.Namespace`` and returns an exit code; it prints
for a person (libraries below only log).
"""
