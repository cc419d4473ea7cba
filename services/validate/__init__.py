"""`kinestream validate`: compare a recorded session with an OptiTrack Motive export (paper 2.3)."""
