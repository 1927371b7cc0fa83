"""Analysis of flight records: replay, report and figures."""
