"""The hand-design study (SOMO Appendix C): variants of one hand, trained only through the
morphology-prior path by fine-tuning the current model, evaluated on the held-out objects."""
