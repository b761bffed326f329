"""Subcommands of ``dance2video-train``, one module each."""
