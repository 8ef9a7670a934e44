"""Planning: the CEM (``cem``), its sort-free elite selection (``pallas_select``), the real-time
driver (``realtime``) and the latent policy that encodes an observation and plans (``policy``)."""
