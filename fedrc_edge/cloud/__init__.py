"""The cloud: round 0's global (`first_global.init_global`), the merge of a round's edge
checkpoints (`cloud_round.merge`), and what it checks before an edge's claims weigh
(`screening`, pure)."""
