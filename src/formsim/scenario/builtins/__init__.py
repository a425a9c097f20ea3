"""Built-in scenario files (TOML), loaded by name with :func:`formsim.load_scenario`."""
