{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "c3bfa2deb448247ecc5267282c3d5b96b293475decc544b275870f41ca3e93dc",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "p0RZq84VMCh9X4rbIa7wMuDPwcYLpEvQc3cscFNp+7ButOJwp9juu6FXZmyTokOzWKLOkNGLlRKs9WiU8bEcBQ=="
}
