"""CasMVSNet trained semi-supervised (SDA-MVS objective); depth prediction, fusion and evaluation."""
