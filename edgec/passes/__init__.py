"""Built-in passes, one file each."""
