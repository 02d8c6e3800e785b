{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "f68b8cb702d01c15538a81585f9fd1fc3c1ece3197d8b7dfc0d6df2d44528d49",
  "key_id": "8ab435ed14df16e0",
  "signature": "wI1GQyJHEH9Kp7HkEr+QaOW9YWPBjfq+zvVCm9T2lGGfH3mcWUfUsvEsuh3mTPf2ax7/Lyo6HohWvn+T92t6BA=="
}
