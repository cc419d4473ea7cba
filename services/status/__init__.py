"""`kinestream status`: is every service of a site running, and is anything wrong?"""
