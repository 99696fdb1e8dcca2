"""Watching a federation: `fedrc status`'s document, the static status page made from it,
and the Prometheus metrics file of the runners."""
