"""Message schemas and codec, the radio link model, and (only here) Zenoh."""
