"""Subcommands of ``dance2video``, one module each."""
