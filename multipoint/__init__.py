"""multipoint: Multipoint-BAX core."""
