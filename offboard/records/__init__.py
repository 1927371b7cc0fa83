"""Flight records: the run folder's writer and reader, and the tlog format."""
