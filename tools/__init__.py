"""Tools around the two processes: synthetic sequences and the replay of recordings."""
