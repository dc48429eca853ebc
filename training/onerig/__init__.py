"""One Rig training side: rigs -> data -> models -> train -> export."""
__version__ = "0.1.0"
