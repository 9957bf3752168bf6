"""``slamkit batch``: many logs x many configs as one set of named runs and one comparison table."""
