"""What every forecaster shares: windows, the Forecaster registry, ego and agent motion, training."""
