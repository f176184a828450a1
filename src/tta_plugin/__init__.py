"""TTA: test-time adaptation of normalisation layers before chunk inference."""
