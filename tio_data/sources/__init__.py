"""Getting the sources: the catalog of where each is published, the lock of what landed
on disk, and the transfer layer that fetches them (``tio-data sources list|check|fetch``)."""
