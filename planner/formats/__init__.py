"""The typed tables of the input formats (requests, vehicles, poses, regions, maps), their file loader and the work bounds every input is held to."""
