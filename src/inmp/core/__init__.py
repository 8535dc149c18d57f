"""What every layer shares, importing nothing above it: the Sample / Batch contract
(``sample``), the BEV grid (``grid``), the camera rig and its camera names (``rig``), and box
geometry in one field layout (``boxes``). world/, data/, model/ and metrics/ import from here,
never from each other's contract."""
