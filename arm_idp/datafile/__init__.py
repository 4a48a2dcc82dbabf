"""The dataset file (docs/spec.md §6), one job per module: `format` (layout, version, validation),
`writer` (atomic writing), `duplicates` (no translated copies across splits), `merge` (shards ->
the single run's file). The torch reader is `arm_idp.dataset`. Nothing here imports torch."""
