"""SFT data, full-parameter SFT and physics-informed GRPO of a small causal LM (paper 2.3, S4).

Submodules are imported on demand (``python -m trainer --help`` lists the commands);
only ``trainer.data`` touches jaxsim, the training processes never import JAX.
"""
