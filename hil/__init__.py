"""archer hil."""
