"""Dataset loaders (View-of-Delft, Astyx HiRes2019), transforms and collate."""
