"""OPTED closed-loop fine-tuning: FIFO buffer, losses, baselines, experiments, bag capture and replay, and the graph launcher."""
