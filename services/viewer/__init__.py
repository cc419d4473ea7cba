"""`kinestream view`: live rerun view of every bed (paper stage 5)."""
