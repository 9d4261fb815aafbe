"""Neural Deformation Pyramid back-end (Li & Harada, NeurIPS 2022), faithful to the reference."""
