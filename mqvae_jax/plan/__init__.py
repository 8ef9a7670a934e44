"""Planning: the CEM (``cem``), the terminal value and termination of its rollout (``hooks``), its
sort-free elite selection (``pallas_select``), the real-time driver (``realtime``), many episodes
at once (``batched``) and the latent policy that encodes an observation and plans (``policy``)."""
