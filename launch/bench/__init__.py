"""``corral bench``: the sections, the transport floor probe, generated teams."""
