"""Files copied verbatim into tiny OpenVLA-layout checkpoints (their own model code, loaded with
trust_remote_code from the local directory, exactly like a real ECoT checkpoint's)."""
