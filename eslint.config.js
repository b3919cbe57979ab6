// ESLint for the doctor's page (src/vrmi/web, browser ES modules) and the Node scripts that
// drive it in the browser tests (tests/js, whose page.evaluate callbacks run in the page).
import js from '@eslint/js';
import globals from 'globals';

export default [
  js.configs.recommended,
  {
    languageOptions: { ecmaVersion: 2022, sourceType: 'module' },
    rules: {
      'no-unused-vars': ['error', { args: 'after-used', caughtErrors: 'all' }],
      'no-shadow': 'error',
      'prefer-const': 'error',
      'no-var': 'error',
      eqeqeq: 'error',
    },
  },
  { files: ['src/vrmi/web/**/*.js'], languageOptions: { globals: globals.browser } },
  { files: ['tests/js/**/*.mjs'], languageOptions: { globals: { ...globals.node, ...globals.browser } } },
];
