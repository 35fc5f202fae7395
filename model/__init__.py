"""The object-induced evidential model: network, evidential math, registry, checkpoints.

Imports torch; never imported by ``bddoia --help`` or the data commands.
"""
