"""The ``drhcc`` command line (also ``python -m sim.cli``)."""
