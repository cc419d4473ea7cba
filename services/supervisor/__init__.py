"""`kinestream run` and `kinestream demo`: the clinic's pipeline as supervised processes."""
