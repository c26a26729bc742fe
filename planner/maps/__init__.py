"""Occupancy-grid maps: images, the route and the convex regions of a corridor found on a map."""
