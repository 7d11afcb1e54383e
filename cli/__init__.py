"""The prefeval command line (click); the entry point is ``prefeval``."""
