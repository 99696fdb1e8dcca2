"""The edge: an edge's round (`edge_round.ingest`), a vehicle's local update (`training`),
the frames kept from the statistics pass (`frames`), where vehicles train (`executors`), and
the strategy state kept between rounds (`state_dir`)."""
