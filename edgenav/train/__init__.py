"""Training: DAgger imitation of an expert (stage 1), QLoRA on the NF4 backbone (stage 2), and
the calibrations (tau, DeeR-VLA thresholds) that turn the two into the seven shipped variants."""
