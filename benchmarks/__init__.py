"""Performance benchmarks: each module prints a table of figures and same-run ratios."""
