"""The frozen shape encoder (TripoSG VAE architecture): model, checkpoints, corpus, pretraining, embeddings."""
