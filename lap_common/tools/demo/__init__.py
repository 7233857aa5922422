"""``lap demo``: the paper's eight-figure experiment through the live services."""
