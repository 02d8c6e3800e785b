{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "8e6e86573f7da863f1002a251cb16069673f8925802c4fa13c6572f027272132",
  "key_id": "ff91e6ed2f0be265",
  "signature": "5E/u8iAhJ2bJYuhDenDxbJ3ZJAbmA2cuB2H5EBWDoBJE6yBh/8fy9vmeWf5tHdYUAAbkYMRk/Yo+VgiZ7bcxAQ=="
}
