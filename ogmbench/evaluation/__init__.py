"""The common evaluator: metrics, agent and motion scores, results records, shards, leaderboard and figures."""
