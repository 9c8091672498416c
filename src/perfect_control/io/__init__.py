"""Files users already have: plant files (TOML, JSON) and trajectories (CSV, JSON).
"""
