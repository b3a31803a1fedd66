"""Data package: the bundled scenario TOML files, shipped as ``needlesim.scenarios``."""
