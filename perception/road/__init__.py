"""The road from depth: plane and learned segmenters, centre line, road end, the mapper."""
