"""``gimc bench``: the live loop measured stage by stage, against the machine's floor."""
