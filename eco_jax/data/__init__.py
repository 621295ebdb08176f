"""Real driving logs: windows and histories (``logs``), and the files they come from (``io``)."""
