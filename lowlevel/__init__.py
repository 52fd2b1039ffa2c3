"""archer lowlevel."""
