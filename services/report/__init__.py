"""`kinestream report`: PNG + HTML report of a recorded session for the physiotherapist."""
