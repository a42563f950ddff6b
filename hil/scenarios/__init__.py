"""This folder ships inside the package as ``shsts_rt.scenarios`` (pyproject.toml, shsts_rt/paths.py)."""
