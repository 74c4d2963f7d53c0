"""The process around the model: allocator, persistent compile cache, cache folder, several processes."""
