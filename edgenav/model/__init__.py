"""The navigation LAM (OpenVLA-shaped), its exit heads and policies, variants and exports."""
