"""The stability test: simulator assets and bodies, the protocol, closing targets, workers, resume parts."""
