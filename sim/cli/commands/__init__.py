"""One module per ``drhcc`` command: ``add_parser(sub)`` sets up its options and ``run``
is its body."""
