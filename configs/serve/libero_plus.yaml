# LIBERO-Plus policies are served like LIBERO ones.
defaults:
  - libero
  - _self_
