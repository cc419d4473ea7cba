"""The clinic console: a web page for the people at the beds (issue 13)."""
