"""Session recordings (MCAP): their format and the one reader."""
