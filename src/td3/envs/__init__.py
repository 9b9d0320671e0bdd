"""Environments: the id forms (``ids``, at the bottom), Gymnasium envs made ready for td3 (``make``),
JAX-native envs for the vectorized loop (``native``), and a JAX env as one Gymnasium env (``bridge``)."""
