"""vispos: vision-based positioning for unmanned surface vessels.

Pipeline: sources -> detection -> geometry -> fixes -> filters -> bridges.
"""

__version__ = "0.1.0"
