{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "f7584f32b17a2d21eae829dfe188cf85e8b4f928bfbc946e2dbf28118ee4193f",
  "key_id": "ff91e6ed2f0be265",
  "signature": "xYF+ivu6sMUCQVrKLTuXfyg9ZdrEsniyyXWALWrhFnUi1o7Z7c6u39FBSjQfY5LdUe9vRmLp0VaoMsgcfJXiAg=="
}
