"""From flight logs to metrics, the paper's figures and MCAP."""
