"""btfkit: run a BTF measurement lab end to end."""

__version__ = "0.1.0"
