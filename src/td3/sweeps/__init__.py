"""``td3 sweep`` on Ray Tune: plan the grid (``plan``), run one trial (``trial``), drive Tune (``driver``),
summarize over seeds (``summary``)."""
