"""labkit's click commands, one module per area; `labkit.cli` registers them on the root group.

Each command parses its options, makes one call into the library and prints the result.
"""
