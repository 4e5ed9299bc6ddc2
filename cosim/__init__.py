"""The `cosim` command line: parses, then calls down into experiments/ and orchestrator/."""
