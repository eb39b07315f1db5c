"""What a run leaves behind: the time series CSV and the paper's figures."""
