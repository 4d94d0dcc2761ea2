"""Record the bus to a file, replay a file onto the bus, import CSV feeds as recordings."""
