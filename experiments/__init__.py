"""Entry points: thin command-line wrappers around mfjax library functions."""
