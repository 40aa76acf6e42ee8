"""The design artefact (controllers.npz), written by ``gimc design``."""
