"""The robot: its MJCF model (package data, ``assets/``) and the one reader
of it (``robot``). Imports the controller layer only."""
