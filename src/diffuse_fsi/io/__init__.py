"""Writers and figures. Figures are built from files on disk, never from the live solver."""
