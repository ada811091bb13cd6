"""Motion data: BVH reading/writing, the embedded synthetic corpus, clip catalogs and the MCAP layer."""
