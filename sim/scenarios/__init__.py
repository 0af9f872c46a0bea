"""The bundled scenarios (``*.toml``); ``drhcc scenarios`` lists them."""
