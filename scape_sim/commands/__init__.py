"""One module per ``scape`` sub-command; each registers itself with ``scape_sim.cli.command``."""
