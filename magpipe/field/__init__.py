"""Field models: the Fourier model fitted from data, and the physical Halbach matrix."""
