"""Data shipped with spp: the default strategy table (strategies.json)."""
