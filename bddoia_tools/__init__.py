"""bddoia: clean, split, train, audit and report on BDD-OIA (HRI '24, evidential uncertainty)."""

__version__ = "0.1.0"
