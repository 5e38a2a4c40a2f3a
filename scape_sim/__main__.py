"""``python -m scape_sim`` is the ``scape`` command."""

from scape_sim.cli import app

if __name__ == "__main__":
    app(prog_name="scape")
