"""Training the generator package's dance model: ``trainer`` (GeneratorTrainConfig, the step
loop, moves fitted, fp16 export) and ``motion_gan`` (the sequence discriminator and the style
critic that judge its dances in training)."""
