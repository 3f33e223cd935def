"""Analysis of recordings: metrics and summaries (:mod:`.runs`) and plots (:mod:`.plots`)."""
