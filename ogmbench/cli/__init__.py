"""The click application behind the ``ogmbench`` command: thin wrappers over library calls."""
