"""The common evaluator: metrics, results records, shards, the leaderboard and figures."""
