"""The smallest generator the tests train and load: every shape a test needs, nothing more
(1 layer, 16 wide, 1 s windows). A test adds the fields its case is about."""

TINY_GENERATOR = dict(
    d_model=16,
    n_heads=2,
    n_layers=1,
    d_ff=32,
    z_init=4,
    vae_hidden=16,
    conv_channels=(4, 4),
    d_w=4,
    style_heads=2,
    lstm_hidden=16,
    lstm_layers=1,
    window=30,
)

# Twice as wide, no dropout: for tests whose generator must learn a little (train, sample, load).
SMALL_GENERATOR = dict(
    TINY_GENERATOR,
    d_model=32,
    d_ff=64,
    z_init=8,
    vae_hidden=64,
    conv_channels=(8, 8),
    d_w=8,
    lstm_hidden=32,
    dropout=0.0,
)
