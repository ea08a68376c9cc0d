"""Controllers: static optimum, inner current loop, NMPC, baselines."""
