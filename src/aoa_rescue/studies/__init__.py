"""Studies on the fast synthetic path that write tables and figures: the paper's figures (``figures``) and
the adaptive operation against the static plan (``adaptive``)."""
