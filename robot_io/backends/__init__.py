"""Real hardware backends; each imports its vendor SDK lazily in connect()."""
