"""Sub-commands of ``rf-annotate``."""
