"""The bundled fault plans (``*.toml``); ``drhcc faults plans`` lists them."""
