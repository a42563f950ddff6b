"""This folder ships inside the package as ``shsts_rt.defaults`` (pyproject.toml, shsts_rt/paths.py)."""
