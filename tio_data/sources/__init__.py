"""Getting the sources: where each is published (``catalog``), what landed on disk
(``lock``), whether a tree is complete and laid out as the adapters read it (``check``),
what a recipe needs (``listing``). ``tio-data sources fetch`` (``transfer/``) writes its
files through ``lock``."""
