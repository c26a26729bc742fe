"""Views of plan documents: plots, the Foxglove scene and its MCAP, scene pictures."""
