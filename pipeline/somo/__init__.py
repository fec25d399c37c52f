"""The SOMO model: training examples, denoiser, diffusion schedule, guidance, trainer, sampler."""
