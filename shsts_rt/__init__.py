"""shsts-rt: real-time fuel/air flow control (NSMPC + fuzzy-PI cross-coupling) for the SHSTS rig."""

__version__ = "0.1.0"
