"""Where bytes go: locations (a path or an object-store URL), ranged reads, atomic and
create-only writes, bounded reads of small files and JSON, the TOML files a user writes,
and the guards that keep a command's outputs off its inputs."""
