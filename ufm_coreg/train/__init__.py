"""UFM training: datasets, augmentation + GT matrix, losses, freeze schedules and the trainer.

Light to import; torch is imported by the modules that need it (losses, freeze, trainer).
"""
