"""Camera-based driving students and their behaviour-cloning pre-training."""
