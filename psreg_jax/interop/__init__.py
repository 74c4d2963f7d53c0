"""The official code's side: weights conversion (`convert`) and the parity report (`parity`)."""
