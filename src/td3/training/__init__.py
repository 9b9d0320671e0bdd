"""Training: the run lifecycle every loop shares (``lifecycle``), the classic host loop (``classic``), the
vectorized loop (``vector``), seeds in parallel processes (``parallel``) and the memory check (``memory``)."""
