"""Data package: the MJCF scene files and assets, shipped as ``needlesim.sim``."""
