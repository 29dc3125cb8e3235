"""The paper's experiments: grids of in-process training runs, test-time evaluation, and the report."""
