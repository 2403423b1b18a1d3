"""`fleet demo`: the simulated fleet end to end (``run``) and its HTML report (``report``)."""
