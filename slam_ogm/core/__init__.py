"""The core layer: errors, bounds on user numbers, SE(2) algebra, the laser scan container, grid geometry, reusable buffers and progress bars. Imports nothing else of the package."""
