"""Subcommands of the `archer` CLI (one module each, see deploy.cli)."""
