"""Top layer: the `pipeline` command, demonstration sources, the encode job and `run`."""
