"""Byte-level I/O: files and atomic writes, confined reads, streaming readers, JSON
documents, the shard tar writer, the JPEG codecs."""
