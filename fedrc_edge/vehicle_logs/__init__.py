"""Vehicle logs: MCAP records, image messages, reading, writing, and fleet statistics."""
