"""Monte Carlo sweeps on Ray: ``uavtrack sweep SPEC.toml`` (docs/sweeps.md).

``spec`` turns a spec into keyed tasks, ``task`` runs one (record + replay, or fly, then the
report) into its own folder, ``driver`` sends them to Ray and resumes, ``results`` merges them.
"""
