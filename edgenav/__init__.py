"""edgenav: EdgeNav-QE (NF4 QLoRA backbone + entropy-gated early exit) for LAM-based navigation."""
