"""archer core: robot parameters, the S³/SO(3) toolkit, the wire schema, config loading (numpy + msgspec only)."""
