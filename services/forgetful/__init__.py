"""forgetful: context estimators for adaptive RL, trained over rounds with random data deletion."""

__version__ = "0.1.0"
