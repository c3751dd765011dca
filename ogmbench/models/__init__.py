"""What every forecaster shares: windows of a store, the Forecaster protocol and registry, ego and agent motion, training."""
